"""``rtdom eval control --draws K``: each seed's goal with K exploration draws.

The episodes are real lockstep runs (MuJoCo world, loop, controller, IK, envelope) of half a
simulated second, so the file runs in CI; the summary arithmetic is also checked on
constructed results.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from rtdom.tasks.catalogue import HELD_OUT_FIRST_SEED, TASKS
from rtdom.tasks.eval_control import (
    CONTROLLERS,
    episode_specs,
    format_table,
    main,
    paired,
    run_specs,
    summary_table,
    trace_name,
)
from rtdom.tasks.study import SEED_LIMIT, EpisodeResult, explore_seed, run_episode

SHORT = dataclasses.replace(TASKS["towel_bend"], time_limit_s=0.5)
SMOKE = ["--task", "towel_bend", "--time-limit", "0.5", "--explore-ticks", "20"]


def test_a_draws_exploration_seed_differs_between_draws_and_seeds_and_draw_0_is_the_seed() -> None:
    seeds = [0, 1, 7, 1000, 1019, SEED_LIMIT - 1]
    draws = range(4)
    xs = {(s, k): explore_seed(s, k) for s in seeds for k in draws}
    assert all(xs[s, 0] == s for s in seeds)  # draw 0: today's episode
    assert len(set(xs.values())) == len(xs)  # no two (seed, draw) share a generator
    assert all(x >= SEED_LIMIT for (_, k), x in xs.items() if k > 0)  # never a draw-0 seed
    # It is the SeedSequence key [seed, draw]: the generators' streams differ.
    first = {x: np.random.default_rng(x).standard_normal(3).tolist() for x in xs.values()}
    assert len({tuple(v) for v in first.values()}) == len(xs)
    assert first[xs[1000, 2]] == np.random.default_rng([1000, 2]).standard_normal(3).tolist()
    with pytest.raises(ValueError, match="draw: must be >= 0"):
        explore_seed(1000, -1)
    with pytest.raises(ValueError, match="seed: must be in"):
        explore_seed(SEED_LIMIT, 1)


def test_deterministic_controllers_run_once_under_draws_3() -> None:
    ctls = [CONTROLLERS[c] for c in ("fogpr", "gpr", "offline", "jacobian", "linear")]
    specs = episode_specs([SHORT], ctls, [1000, 1001], draws=3)
    runs = {
        c.name: [(s.seed, s.draw) for s in specs if s.variant == f"towel_bend/{c.name}"]
        for c in ctls
    }
    for name in ("fogpr", "gpr", "offline"):  # random given the goal: 3 draws per seed
        assert runs[name] == [(1000, 0), (1000, 1), (1000, 2), (1001, 0), (1001, 1), (1001, 2)]
    for name in ("jacobian", "linear"):  # deterministic given the goal: once
        assert runs[name] == [(1000, 0), (1001, 0)]
    # --draws 1 is the spec list without draws, spec for spec.
    assert episode_specs([SHORT], ctls, [1000, 1001], draws=1) == episode_specs(
        [SHORT], ctls, [1000, 1001]
    )
    with pytest.raises(ValueError, match="draws: must be >= 1"):
        episode_specs([SHORT], ctls, [1000], draws=0)


def test_draws_below_1_are_refused_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    for bad in ("0", "-2"):
        assert main([*SMOKE, "--draws", bad]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--draws must be >= 1" in err
    assert main([*SMOKE, "--draws", "2", "--seed", "-1"]) == 2
    assert "--draws > 1 needs seeds in [0, 2**32)" in capsys.readouterr().err


def test_draw_0_is_the_episode_without_draws_and_draw_1_another_exploration() -> None:
    (plain,) = episode_specs([SHORT], [CONTROLLERS["fogpr"]], [HELD_OUT_FIRST_SEED])
    d0, d1 = episode_specs([SHORT], [CONTROLLERS["fogpr"]], [HELD_OUT_FIRST_SEED], draws=2)
    assert d0 == plain and d1 == dataclasses.replace(plain, draw=1)
    r, r0, r1 = run_episode(plain), run_episode(d0), run_episode(d1)
    assert r0.to_dict() == r.to_dict()
    assert r.draw == 0 and r.explore_seed == HELD_OUT_FIRST_SEED
    assert r1.draw == 1 and r1.explore_seed == explore_seed(HELD_OUT_FIRST_SEED, 1)
    # The same goal, a different exploration: the episode's path differs.
    assert r1.offsets_m == r.offsets_m and r1.start_error == r.start_error
    assert r1.errors != r.errors
    # Trace names: draw 0 keeps today's name.
    assert trace_name(d0) == f"towel_bend/fogpr/seed-{HELD_OUT_FIRST_SEED}.mcap"
    assert trace_name(d1) == f"towel_bend/fogpr/seed-{HELD_OUT_FIRST_SEED}-draw-1.mcap"


@pytest.mark.timeout(600)
def test_draws_2_give_the_same_summary_in_a_pool_and_in_one_process(tmp_path: Path) -> None:
    """One seed, FO-GPR, the offline GP and the Jacobian, two draws, in a pool of two
    workers and again in this process: the same episodes and the same summaries; the
    Jacobian ran once per seed and says so."""
    out = tmp_path / "eval.json"
    args = [*SMOKE, "--controller", "fogpr,offline,jacobian", "--seeds", "1", "--draws", "2"]
    assert main([*args, "--workers", "2", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["draws"] == 2
    assert doc["random_given_goal"] == {
        "towel_bend/fogpr": True,
        "towel_bend/offline": True,
        "towel_bend/jacobian": False,
    }
    s = doc["summaries"]
    assert (s["towel_bend/fogpr"]["draws"], s["towel_bend/fogpr"]["episodes"]) == (2, 2)
    assert (s["towel_bend/jacobian"]["draws"], s["towel_bend/jacobian"]["episodes"]) == (1, 1)
    assert len(s["towel_bend/offline"]["draw_reached"]) == 2
    assert [(e["variant"], e["draw"]) for e in doc["episodes"]] == [
        ("towel_bend/fogpr", 0),
        ("towel_bend/fogpr", 1),
        ("towel_bend/offline", 0),
        ("towel_bend/offline", 1),
        ("towel_bend/jacobian", 0),
    ]
    tasks = [dataclasses.replace(TASKS["towel_bend"], time_limit_s=0.5, explore_ticks=20)]
    ctls = [CONTROLLERS[c] for c in ("fogpr", "offline", "jacobian")]
    specs = episode_specs(tasks, ctls, [1000], time_limit_s=0.5, explore_ticks=20, draws=2)
    in_process = list(run_specs(specs, workers=1))
    assert [r.to_dict() for r in in_process] == doc["episodes"]

    def canon(x: object) -> str:  # NaN-safe comparison through JSON
        return json.dumps(json.loads(json.dumps(x)), sort_keys=True)

    assert canon(summary_table(in_process, tasks, ctls)) == canon(s)
    assert canon(paired(in_process, tasks[0])) == canon(doc["paired"]["towel_bend"])


def _result(variant: str, seed: int, draw: int, time_s: float | None) -> EpisodeResult:
    ticks = round(time_s * 30) if time_s is not None else 600
    return EpisodeResult(
        obj="towel",
        variant=variant,
        seed=seed,
        reached=time_s is not None,
        ticks=ticks,
        time_s=time_s,
        start_error=0.05,
        final_error=0.002 if time_s is not None else 0.01,
        min_error=0.002,
        max_error=0.05,
        ik_failures=0,
        envelope_clamps=0,
        step_clamps=0,
        learned=ticks,
        offsets_m=[[0.0] * 3] * 2,
        draw=draw,
    )


def test_the_summary_over_draws_and_the_paired_line_on_constructed_results() -> None:
    """FO-GPR three draws on seeds 1-4, the Jacobian once: success over all runs, the spread
    per draw, and the paired comparison with a failed draw counting as slowest."""
    fo = {  # seed -> FO-GPR's times per draw (None: failed)
        1: (1.0, 2.0, 3.0),  # median 2.0 against the Jacobian's 3.0: faster
        2: (4.0, None, 5.0),  # median 5.0 (the failure is the slowest) against 4.0: slower
        3: (1.0, None, None),  # reached once in three: not a reached seed
        4: (2.0, 2.0, 2.0),  # against a failed Jacobian: not paired
    }
    jac = {1: 3.0, 2: 4.0, 3: 1.0, 4: None}
    rs = [_result("towel_bend/fogpr", s, d, t) for s, ts in fo.items() for d, t in enumerate(ts)]
    rs += [_result("towel_bend/jacobian", s, 0, t) for s, t in jac.items()]
    task = TASKS["towel_bend"]
    ctls = [CONTROLLERS["fogpr"], CONTROLLERS["jacobian"]]
    s = summary_table(rs, [task], ctls)
    f = s["towel_bend/fogpr"]
    assert (f["episodes"], f["reached"], f["draws"]) == (12, 9, 3)
    assert f["time_p50_s"] == 2.0  # over the 9 reached runs
    assert f["draw_reached"] == [4, 2, 3]
    assert f["draw_time_p50_s"] == [1.5, 2.0, 3.0]
    assert f["failed_runs"] == [[2, 1], [3, 1], [3, 2]]
    assert s["towel_bend/jacobian"]["draws"] == 1
    p = paired(rs, task)
    assert (p["seeds"], p["both_reached"], p["faster"], p["slower"]) == (4, 2, 1, 1)
    assert p["median_diff_s"] == 0.0  # median of -1.0 and +1.0
    table = format_table(s)
    assert "succ/draw" in table and "2-4/4" in table and "1.50-3.00" in table
    assert "3 (2/3)" in table
    # Without draws the table has no draw columns (the table as before).
    one = summary_table([r for r in rs if r.draw == 0], [task], ctls)
    assert "succ/draw" not in format_table(one)
    assert math.isnan(paired([], task)["median_diff_s"])
