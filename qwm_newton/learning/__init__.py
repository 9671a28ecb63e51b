"""Learning: the world model (``world_model/``, PyTorch only), the Adaptive Reward Normaliser, the sequence
replay, the QWM trainer, PPO and its variants (``ppo/``), checkpoints, run folders, multi-GPU and signals."""
