"""Flax models: PIN (pin.py) and the matchers (topicfm, xfeat), each with its config and converter."""
