"""lumos_bridge: the simulator side of lumos.

Tasks and transformations (`tasks`), the source tasks (`sources`), the CPU backend
(`backend_cpu`, MuJoCo C stepping via `mujoco.rollout`), the adapter for a user's own
Gymnasium target env (`gym_adapter`), and the iceoryx2 process around them (`sim`, `wire`).
Entry point: `lumos_bridge.tasks.make_simulator(task, role, nthreads, target_env, source)`.
"""
