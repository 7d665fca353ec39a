"""The offline experiments' worker pool: job order kept, bad counts refused, Ray optional."""

from __future__ import annotations

import importlib.util
import operator

import pytest

from rtdom.tasks.dagger import main_train as dagger_main_train
from rtdom.tasks.eval_control import main as eval_control_main
from rtdom.tasks.pool import WorkerPool, check_ray, check_workers


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_back_in_job_order(workers: int) -> None:
    jobs = [-5, 3, -1, 8, -13, 2, 0]
    with WorkerPool(workers) as pool:
        assert pool.backend == ("inline" if workers == 1 else "local")
        assert list(pool.map(operator.neg, jobs)) == [5, -3, 1, -8, 13, -2, 0]
        # The processes outlive one map: a second one reuses them.
        assert list(pool.map(abs, jobs)) == [abs(j) for j in jobs]


@pytest.mark.parametrize("bad", [0, -2, 1.5, True, "2"])
def test_a_bad_worker_count_names_the_valid_choices(bad: object) -> None:
    with pytest.raises(ValueError, match=r"workers: must be an integer >= 1 .*--ray ADDRESS"):
        check_workers(bad)
    with pytest.raises(ValueError, match="workers: must be an integer >= 1"):
        WorkerPool(bad)  # type: ignore[arg-type]


def test_eval_control_refuses_a_bad_worker_count(capsys: pytest.CaptureFixture[str]) -> None:
    assert eval_control_main(["--task", "towel_bend", "--workers", "0"]) == 2
    assert "--workers: must be an integer >= 1" in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="Ray is installed")
def test_without_ray_the_ray_backend_is_refused_saying_how_to_install_it(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(ValueError, match=r"ray: Ray is not installed.*rtdom\[ray\]"):
        WorkerPool(ray_address="local")
    # Refused before anything runs, by each command that takes --ray.
    assert eval_control_main(["--task", "towel_bend", "--ray", "auto"]) == 2
    assert "--ray: Ray is not installed" in capsys.readouterr().err
    assert dagger_main_train(["--task", "bent", "-o", "unused.rtdom", "--ray", "auto"]) == 2
    assert "--ray: Ray is not installed" in capsys.readouterr().err


def test_an_empty_ray_address_is_refused() -> None:
    with pytest.raises(ValueError, match="ray: an address"):
        check_ray("")
