"""Learning: the batched surrogate environment, its rsl-rl and Gymnasium faces, the policy
network, A2C and PPO training, ONNX export and evaluation."""
