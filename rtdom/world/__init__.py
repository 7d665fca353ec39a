"""What the simulated world *is*: objects, the scripted human, markers, and its config.

Layer 1 (beside control, perception, motion, transport): pure data and geometry on numpy,
no MuJoCo. :mod:`rtdom.hal.scene` and :mod:`rtdom.hal.world` build and run the MuJoCo world
from these facts; perception reads the marker geometry; tasks and tests read the same facts.

- :mod:`rtdom.world.config` — the ``[world]`` config section (object, rates, camera, human).
- :mod:`rtdom.world.objects` — per-object vertices, grasps, markers, holes, pegs.
- :mod:`rtdom.world.markers` — marker colours and the marker-sphere radius formula.
- :mod:`rtdom.world.human` — the scripted human holding the cloth's far corners.

Importing this package imports nothing; import the submodule you need.
"""
