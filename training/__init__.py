"""Learners of the paper: DQN, Dueling and C51-Dueling with n-step returns, for independent (IP) or shared (SP)
policies, and the in-process trainer, metrics, plots and checkpoints around them. Nothing here imports zenoh.

Start here::

    from training.config import make_config
    from training.trainer import train
    train(make_config("c51-duel", "cpu", scenario="s1", steps=100_000), "runs/c51-duel-ip-s1")

An agent process drives a ``training.learner.Learner`` through its ``UavStream.step`` exactly as the
trainer does.
"""
