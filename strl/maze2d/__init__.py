"""D4RL maze2d-umaze-v1 (paper section 5, DESIGN section 5), one module an idea:

- `reader`: read and check a maze2d HDF5 file, turn its stream into STRL trajectories.
- `generator`: regenerate such a file with MuJoCo and D4RL's waypoint controller.
- `env`: closed-loop evaluation of a policy in the MuJoCo maze, with the D4RL score.
- `command`: `strl-data maze2d` (generate or check a file).

MuJoCo is needed only by `generator` and `env`, and only when they run.
"""

__all__: list[str] = []
