"""Distributed training: mesh, sharding rules, optimizer, train state, step, checkpoints, metrics."""
