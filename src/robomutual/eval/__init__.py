"""Evaluation of a trained policy in simulation with prompts of either modality."""
