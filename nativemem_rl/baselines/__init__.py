"""Baselines to compare NativeMEM with: a dense-history policy and Stable-Baselines3 PPO."""
