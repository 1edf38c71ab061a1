"""Tests of torchrl_pcm.planning."""
