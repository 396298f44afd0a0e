"""MADDPG with curriculum learning (torch): networks, replay buffer, updates, curriculum, trainer, checkpoints."""
