"""Learning: the batched surrogate environment, its rsl-rl and Gymnasium faces, the policy
network, A2C and PPO training, ONNX export and evaluation.

Importing this package registers the Gymnasium environment `koi/PathFollowing-v0` (Gymnasium 1.x
has no plugin discovery), so `import koi.services.policy.learn; gymnasium.make("koi/PathFollowing-v0")`
works, as does `gymnasium.make("koi.services.policy.learn:koi/PathFollowing-v0")` without the import.
"""

try:
    from koi.services.policy.learn.gym_env import register as _register
except ModuleNotFoundError:  # gymnasium is a learning extra
    pass
else:
    _register()
