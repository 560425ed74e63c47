"""D4RL maze2d-umaze-v1 (paper section 5, docs/maze2d.md), one module an idea:

- `task`: the reader's config, the discrete action labels and the D4RL score.
- `reader`: read and check a maze2d HDF5 file, turn its stream into STRL trajectories (and evaluate them).
- `generator`: regenerate such a file with MuJoCo and D4RL's waypoint controller.
- `env`: closed-loop evaluation of a policy in the MuJoCo maze, with the D4RL score.
- `mixed`: the grid mazes and maze2d in one dataset.
- `command`: `strl-data maze2d` (generate or check a file).
- `source`: the `maze2d` and `maze+maze2d` entries of the data-source registry (`strl.sources`).

MuJoCo is needed only by `generator` and `env`, and only when they run.
"""

__all__: list[str] = []
