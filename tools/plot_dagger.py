"""DAgger's error per iteration for several forest models, as a table and a PNG.

    .venv/bin/python tools/plot_dagger.py integrated.rtdom precluded.rtdom -o precluded.png

The paper's figure of the *precluded* variant (the forest grown in the first iteration only,
then just its leaf actions learned by imitation: ``rtdom train forest --policy forest
--precluded``) against the *integrated* one (the forest grown again every iteration: ``rtdom
train forest --policy forest``). Each model file holds its training's per-iteration figures
(``meta["dagger_iterations"]``, :func:`rtdom.tasks.dagger.run_dagger`); this reads them, so
nothing is trained or run here. Plotted per iteration: the on-policy
``relative_action_error`` (the previous iteration's policy on the frames this iteration
visited: held-out frames for that policy; none for iteration 1) and the fit on the
aggregated training frames. Each model's label is its file name plus "precluded" or
"integrated" from its DAgger parameters.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

ON_POLICY = "on_policy_relative_action_error"
TRAIN = "train_relative_action_error"


def series(path: Path) -> tuple[str, list[dict[str, Any]]]:
    """A model file's label and its per-iteration rows."""
    from rtdom.control.forest import ForestModel

    model = ForestModel.load(path)
    rows = model.meta.get("dagger_iterations")
    if not isinstance(rows, list) or not rows:
        raise SystemExit(f"{path}: no DAgger iterations in the model (trained by rtdom train?)")
    dagger = model.meta.get("dagger", {})
    kind = "precluded" if isinstance(dagger, dict) and dagger.get("precluded") else "integrated"
    return f"{path.stem} ({kind}, {model.policy})", rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("models", nargs="+", type=Path, help="forest model files (rtdom train forest)")
    p.add_argument("-o", "--output", type=Path, default=None, help="write the figure (PNG)")
    a = p.parse_args(argv)
    data = [series(m) for m in a.models]
    print(f"{'model':<44} {'iteration':>9} {'on-policy %':>12} {'train fit %':>12} {'leaves':>8}")
    for label, rows in data:
        for r in rows:
            on = r.get(ON_POLICY)
            print(
                f"{label:<44} {r['iteration']:>9} {'-' if on is None else f'{on:.3f}':>12} "
                f"{r.get(TRAIN, float('nan')):>12.3f} {r.get('n_leaves', 0):>8}"
            )
    if a.output is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import MaxNLocator

        fig, ax = plt.subplots(figsize=(6.4, 4.0))
        for k, (label, rows) in enumerate(data):
            colour = f"C{k}"
            on = [(r["iteration"], r[ON_POLICY]) for r in rows if ON_POLICY in r]
            if on:
                ax.plot(*zip(*on, strict=True), "o-", color=colour, label=f"{label}: on-policy")
            fit = [(r["iteration"], r[TRAIN]) for r in rows if TRAIN in r]
            ax.plot(*zip(*fit, strict=True), "s--", color=colour, alpha=0.6, label="training fit")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("DAgger iteration")
        ax.set_ylabel("relative action error [%]")
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(a.output, dpi=110)
        print(f"wrote {a.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
