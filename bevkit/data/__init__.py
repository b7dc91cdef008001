"""Data: the nuScenes dataset through the official devkit, BEV targets, augmentation, synthetic world.

Knows no model, transform or trainer.
"""
