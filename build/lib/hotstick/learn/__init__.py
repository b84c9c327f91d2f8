"""Replay (SumTree, prioritized and uniform), agents (PER-DDPG, DDPG, DQN), training, evaluation, export."""
