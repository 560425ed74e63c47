"""What runs under the second interpreter: the Python 3.10 Lava environment (`make lava-env`,
`.venv-lava`: lava-nc 0.10.0, numpy<2, lava-dl 0.6.0 installed --no-deps, no torch).

Nothing here imports torch, directly or through a project module (tests/test_layering.py checks
it): these modules import only numpy, h5py, lava, each other and the torch-free
`strl.export.loihi.fixed_point` and `strl.export.loihi`. The main environment imports `strl.export.loihi.lava.cases` too
(to build and read cases).
    cases       random and edge-case Dense + LIF chains and their npz form
    reference   runs cases in lava-nc's bit-accurate models and records u, v, spikes per step
    netx_run    runs a lava-dl netx file (`strl-export --to netx`) the same way
Each of `reference` and `netx_run` is a command (`python -m strl.export.loihi.lava.<module> ...`) and runs
only where lava is installed; `cases` runs anywhere (`python -m strl.export.loihi.lava.cases ...`).
"""

__all__: list[str] = []
