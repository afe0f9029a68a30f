"""Learned channels as simulator channels: the network-causal recipe and the paper's recipe."""
