"""Key expressions (DESIGN.md table) and the [zenoh] config section."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtdom.schema import ConfigError, build
from rtdom.transport import channels, keys
from rtdom.transport.base import TransportError
from rtdom.transport.config import ZenohConfig, endpoint_is_loopback
from rtdom.transport.session import zenoh_config
from rtdom.transport.testing import loopback_auth


def test_keys_match_the_design_table() -> None:
    assert keys.camera_rgbd() == "rtdom/yumi/camera/rgbd"
    assert keys.features("centroid") == "rtdom/yumi/features/centroid"
    assert keys.all_features() == "rtdom/yumi/features/*"
    assert keys.goal() == "rtdom/yumi/goal"
    assert keys.cmd() == "rtdom/yumi/cmd"
    assert keys.state() == "rtdom/yumi/state"
    assert keys.events() == "rtdom/yumi/events"
    assert keys.deployment() == "rtdom/yumi/**"
    assert keys.state("yumi-2") == "rtdom/yumi-2/state"
    assert channels.joint_targets(keys.DEFAULT_ROBOT) == "rtdom_yumi_joint_targets"
    assert channels.joint_state("lab_b") == "rtdom_lab_b_joint_state"
    assert channels.sim_reference("lab_b") == "rtdom_lab_b_sim_reference"
    assert channels.sim_feedback("lab_b") == "rtdom_lab_b_sim_feedback"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "x?y", "a b", "$*", "é"])
def test_names_cannot_inject_wildcards_or_separators(bad: str) -> None:
    with pytest.raises(ValueError, match=r"^robot: must be 1-64 letters"):
        keys.state(bad)
    with pytest.raises(ValueError, match=r"^feature name: "):
        keys.features(bad)


def test_default_config_is_loopback_peer_without_multicast() -> None:
    cfg = ZenohConfig()
    assert cfg.mode == "peer"
    assert cfg.listen == ("tcp/127.0.0.1:0",)
    assert cfg.connect == ()
    assert cfg.multicast_scouting is False
    assert cfg.access_control is True  # on by default (rtdom.transport.auth)
    conf = zenoh_config(cfg, loopback_auth())
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(conf.get_json("connect/endpoints")) == []
    assert json.loads(conf.get_json("mode")) == "peer"


def test_config_builds_from_toml_tables() -> None:
    cfg = build(ZenohConfig, {"listen": ["tcp/127.0.0.1:7447"], "connect": []}, source="t.toml")
    assert cfg.listen == ("tcp/127.0.0.1:7447",)


@pytest.mark.parametrize(
    ("table", "field", "text"),
    [
        ({"listen": ["tcp/0.0.0.0:7447"]}, "zenoh.listen[0]", "reachable from other hosts"),
        ({"listen": ["127.0.0.1:7447"]}, "zenoh.listen[0]", "not 'protocol/address'"),
        ({"connect": ["bogus/x"]}, "zenoh.connect[0]", "not 'protocol/address'"),
        ({"mode": "client"}, "zenoh.listen", "a client does not listen"),
        ({"mode": "client", "listen": []}, "zenoh.connect", "needs at least one"),
        ({"mode": "router"}, "zenoh.mode", "must be one of"),
        ({"multicast": True}, "zenoh.multicast", "unknown key"),
    ],
)
def test_bad_config_names_the_field(table: dict[str, object], field: str, text: str) -> None:
    with pytest.raises(ConfigError) as info:
        build(ZenohConfig, table, source="rtdom.toml", prefix="zenoh")
    assert info.value.field == field
    assert text in info.value.message


def test_remote_listening_is_an_explicit_choice() -> None:
    cfg = build(ZenohConfig, {"listen": ["tls/0.0.0.0:7447"], "allow_remote": True})
    assert cfg.listen == ("tls/0.0.0.0:7447",)


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("tcp/127.0.3.4:1", True),
        ("tcp/[::1]:7447", True),
        ("tcp/localhost:7447", True),
        ("unixsock-stream//tmp/z.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/192.168.1.5:7447", False),
        ("tls/robot-pc.lab:7447", False),
    ],
)
def test_loopback_detection(endpoint: str, loopback: bool) -> None:
    assert endpoint_is_loopback(endpoint) is loopback


def test_config_file_is_the_base_and_rtdom_fields_override_it(tmp_path: Path) -> None:
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "{ metadata: { name: 'robot-pc' }, scouting: { multicast: { enabled: true } },"
        " listen: { endpoints: ['tcp/0.0.0.0:7447'] } }",
        encoding="utf-8",
    )
    conf = zenoh_config(ZenohConfig(config_file=str(path)), loopback_auth())
    assert json.loads(conf.get_json("metadata"))["name"] == "robot-pc"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_missing_or_broken_config_file_is_a_transport_error(tmp_path: Path) -> None:
    with pytest.raises(TransportError, match=r"does not exist"):
        zenoh_config(ZenohConfig(config_file=str(tmp_path / "nope.json5")), loopback_auth())
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: ", encoding="utf-8")
    with pytest.raises(TransportError, match=r"broken.json5"):
        zenoh_config(ZenohConfig(config_file=str(broken)), loopback_auth())


def test_hub_and_peer_presets() -> None:
    hub = ZenohConfig.listening_on(7447)
    peer = ZenohConfig.connecting_to(7447)
    assert hub.listen == ("tcp/127.0.0.1:7447",) and hub.connect == ()
    assert peer.connect == ("tcp/127.0.0.1:7447",)
    assert peer.listen == ("tcp/127.0.0.1:0",)  # peers must listen to mesh with each other
    with pytest.raises(ValueError, match=r"listen\[0\]: 'tcp/0.0.0.0:1'"):
        ZenohConfig.listening_on(1, host="0.0.0.0")
