"""PPO training, evaluation and reports."""
