"""The versioned model file: atomic writes, and refusal with a reason for every bad file."""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rtdom.control.modelfile import (
    FORMAT_VERSION,
    META_KEY,
    ModelFileError,
    read_model_file,
    write_model_file,
)

SHAPES = {"W": ("N", "D"), "b": ("N",)}


def arrays(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"W": rng.normal(size=(5, 3)), "b": rng.normal(size=5)}


def rewrite_member(path: Path, name: str, data: bytes | None) -> None:
    """Rewrite the zip at ``path`` with member ``name`` replaced (None: removed)."""
    with zipfile.ZipFile(path) as zin:
        items = [(i, zin.read(i.filename)) for i in zin.infolist()]
    with zipfile.ZipFile(path, "w") as zout:
        for info, payload in items:
            if info.filename == name:
                if data is None:
                    continue
                payload = data
            zout.writestr(info, payload)


def npy_bytes(a: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def header(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return json.loads(z[META_KEY].tobytes().decode("utf-8"))


def write_header(path: Path, h: dict) -> None:
    raw = np.frombuffer(json.dumps(h).encode("utf-8"), np.uint8)
    rewrite_member(path, f"{META_KEY}.npy", npy_bytes(raw))


def test_round_trip_keeps_arrays_and_metadata(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    a = arrays()
    meta = {"task": "cloth_straight", "features": "how", "seed": 3, "metrics": {"err": 1e-4}}
    assert write_model_file(p, "forest", a, meta) == p.resolve()
    mf = read_model_file(p, "forest", SHAPES)
    assert mf.kind == "forest" and mf.version == FORMAT_VERSION
    assert mf.meta == meta
    assert mf.created_at.endswith("+00:00")
    for k in a:
        np.testing.assert_array_equal(mf.arrays[k], a[k])
        assert mf.arrays[k].dtype == a[k].dtype


def test_rewrite_is_atomic_and_leaves_no_temporary(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(0), {})
    write_model_file(p, "forest", arrays(1), {"v": 2})
    assert read_model_file(p, "forest").meta == {"v": 2}
    assert sorted(os.listdir(tmp_path)) == ["m.npz"]


def test_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(0), {"v": 1})
    with pytest.raises(ValueError, match="meta"):
        write_model_file(p, "forest", arrays(1), {"bad": float("nan")})
    with pytest.raises(ValueError, match=r"arrays\['W'\]"):
        write_model_file(p, "forest", {"W": np.array([np.inf])}, {})
    assert read_model_file(p, "forest").meta == {"v": 1}
    assert sorted(os.listdir(tmp_path)) == ["m.npz"]


def test_killed_writer_never_exposes_a_partial_file(tmp_path: Path) -> None:
    """A writer killed after writing part of the temporary file leaves the old model intact."""
    import subprocess
    import sys

    p = tmp_path / "m.npz"
    write_model_file(p, "dictionary", {"S": np.zeros((2, 2))}, {"v": 1})
    code = (
        "import os, numpy as np\n"
        "from rtdom.control import modelfile\n"
        "real = np.savez\n"
        "def dying(fh, **kw):\n"
        "    fh.write(b'PK\\x03\\x04partial')\n"
        "    fh.flush()\n"
        "    os._exit(9)\n"
        "np.savez = dying\n"
        f"modelfile.write_model_file({str(p)!r}, 'dictionary', {{'S': np.ones((50, 50))}}, {{}})\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    assert out.returncode == 9
    assert read_model_file(p, "dictionary").meta == {"v": 1}
    # the stale temporary is beside it and is not the model
    assert any(n.startswith(".m.npz.") and n.endswith(".tmp") for n in os.listdir(tmp_path))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="no such file"):
        read_model_file(tmp_path / "none.npz", "forest")


@pytest.mark.parametrize("keep", [0, 100, 0.5])
def test_truncated_file_is_refused(tmp_path: Path, keep: float) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(), {})
    data = p.read_bytes()
    n = int(len(data) * keep) if isinstance(keep, float) else keep
    p.write_bytes(data[:n])
    with pytest.raises(ModelFileError, match="corrupt") as info:
        read_model_file(p, "forest")
    assert info.value.path == str(p)


def test_flipped_byte_in_array_data_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    a = {"W": np.arange(2000, dtype=np.float64)}
    write_model_file(p, "forest", a, {})
    data = bytearray(p.read_bytes())
    i = data.find(np.float64(1000.0).tobytes())
    data[i + 3] ^= 0x10  # still a finite float: only the CRC can tell
    p.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="corrupt"):
        read_model_file(p, "forest")


def test_not_a_model_file(tmp_path: Path) -> None:
    p = tmp_path / "plain.npz"
    np.savez(p, W=np.zeros(3))
    with pytest.raises(ModelFileError, match="not an rtdom model file"):
        read_model_file(p, "forest")
    q = tmp_path / "text.npz"
    q.write_text("hello", encoding="utf-8")
    with pytest.raises(ModelFileError, match="corrupt"):
        read_model_file(q, "forest")


def test_wrong_version_is_refused_with_the_versions(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(), {})
    h = header(p)
    h["version"] = FORMAT_VERSION + 1
    write_header(p, h)
    with pytest.raises(ModelFileError, match=rf"version {FORMAT_VERSION + 1} is not supported"):
        read_model_file(p, "forest")


def test_wrong_format_name_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(), {})
    h = header(p)
    h["format"] = "other"
    write_header(p, h)
    with pytest.raises(ModelFileError, match="format is 'other'"):
        read_model_file(p, "forest")


def test_garbled_metadata_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(), {})
    rewrite_member(p, f"{META_KEY}.npy", npy_bytes(np.frombuffer(b"{not json", np.uint8)))
    with pytest.raises(ModelFileError, match="not valid JSON"):
        read_model_file(p, "forest")
    rewrite_member(p, f"{META_KEY}.npy", npy_bytes(np.zeros(3)))
    with pytest.raises(ModelFileError, match="malformed"):
        read_model_file(p, "forest")


def test_wrong_kind_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "dictionary", arrays(), {})
    with pytest.raises(ModelFileError, match="holds a 'dictionary' model, expected 'forest'"):
        read_model_file(p, "forest")


def test_missing_array_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(), {})
    rewrite_member(p, "b.npy", None)  # the manifest still lists it
    with pytest.raises(ModelFileError, match="missing arrays: b"):
        read_model_file(p, "forest", SHAPES)
    q = tmp_path / "q.npz"
    write_model_file(q, "forest", {"W": np.zeros((5, 3))}, {})  # never written
    with pytest.raises(ModelFileError, match="missing arrays: b"):
        read_model_file(q, "forest", SHAPES)


def test_unexpected_array_is_refused_unless_optional(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", {**arrays(), "extra": np.zeros(2)}, {})
    with pytest.raises(ModelFileError, match="unexpected arrays: extra"):
        read_model_file(p, "forest", SHAPES)
    assert "extra" in read_model_file(p, "forest", SHAPES, optional=("extra",)).arrays


def test_shape_contract_is_enforced(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", {"W": np.zeros((5, 3)), "b": np.zeros(4)}, {})
    with pytest.raises(ModelFileError, match="'b': axis 0 has length 4, but N = 5"):
        read_model_file(p, "forest", SHAPES)
    with pytest.raises(ModelFileError, match="expected 3 dimensions"):
        read_model_file(p, "forest", {"W": ("N", "D", "E"), "b": ("N",)})
    with pytest.raises(ModelFileError, match="axis 1 has length 3, expected 4"):
        read_model_file(p, "forest", {"W": ("N", 4), "b": ("M",)})


def test_nan_array_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(), {})
    bad = arrays()["b"]
    bad[2] = np.nan
    rewrite_member(p, "b.npy", npy_bytes(bad))
    with pytest.raises(ModelFileError, match="array 'b': contains NaN or inf"):
        read_model_file(p, "forest", SHAPES)


def test_array_not_matching_manifest_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(), {})
    rewrite_member(p, "b.npy", npy_bytes(np.zeros(5, dtype=np.float32)))
    with pytest.raises(ModelFileError, match="does not match the manifest"):
        read_model_file(p, "forest", SHAPES)


def test_object_arrays_cannot_be_written_or_read(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="not bool, integer or float"):
        write_model_file(tmp_path / "m.npz", "forest", {"o": np.array(["a"])}, {})
    p = tmp_path / "m.npz"
    write_model_file(p, "forest", arrays(), {})
    import io

    buf = io.BytesIO()
    np.save(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    rewrite_member(p, "b.npy", buf.getvalue())
    with pytest.raises(ModelFileError):  # pickled member: np.load refuses without pickle
        read_model_file(p, "forest", SHAPES)


def test_invalid_kind_and_names_on_write(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="kind"):
        write_model_file(tmp_path / "m.npz", "policy", arrays(), {})  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="invalid array name"):
        write_model_file(tmp_path / "m.npz", "forest", {META_KEY: np.zeros(1)}, {})


def test_the_old_recording_kind_is_gone(tmp_path: Path) -> None:
    """Recordings are MCAP files now (rtdom.tasks.recorder); the model file refuses the kind."""
    with pytest.raises(ValueError, match="kind"):
        write_model_file(tmp_path / "r.npz", "recording", {"S": np.zeros((2, 2))}, {})  # type: ignore[arg-type]
