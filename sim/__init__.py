"""bfm simulator: scenarios, world, rendering, ground truth, the sequence format, the Gym environment.

Importing the package registers the Gymnasium environment ``bfm/Recon-v0`` (sim.env.ReconEnv).
"""

try:  # gymnasium is a dependency; the registration is cheap (the env module loads on make)
    import gymnasium as _gym

    if "bfm/Recon-v0" not in _gym.registry:
        _gym.register(id="bfm/Recon-v0", entry_point="sim.env:ReconEnv")
except ImportError:  # pragma: no cover - a minimal install without gymnasium
    pass
