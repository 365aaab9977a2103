"""Behaviour agents that collect the datasets: multi-task PPO and per-task SAC."""
