"""The task: the batched MJX environment (``env``), its costs and observation (``task``, ``geometry``),
actuators (``actuation``), and the same task for other trainers (``gym_env`` on MuJoCo C, ``brax_env``)."""
