"""The top floor: experiments and applications built on the runtime.

The paper's cloth tasks and their expert (:mod:`~rtdom.tasks.cloth_tasks`), goal shapes
(:mod:`~rtdom.tasks.shapes`), DAgger training and evaluation (:mod:`~rtdom.tasks.dagger`),
closed-loop tracking (:mod:`~rtdom.tasks.tracking`), recordings
(:mod:`~rtdom.tasks.recorder`) and the demo (:mod:`~rtdom.tasks.demo`). Nothing below this
package imports it (``tests/test_layers.py``).
"""
