"""Subcommands of the learning core: train, classify, evaluate, info, simulate."""
