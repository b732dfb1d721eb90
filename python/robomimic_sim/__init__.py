"""robosuite (1.5.2, mujoco 3.3.7) side of diffpolicy's robomimic tasks.

Modules: envs (making the tasks, observations, absolute goals), worker (the bridge worker, see
crates/robomimic/BRIDGE.md), experts (scripted demonstrators), demos (robomimic hdf5 writer),
replay (replay check). Run as `cd python && $VENV/bin/python -m robomimic_sim.<module>`.
"""
