"""Tests of the `vitas-hf` commands, one file per command (and per input kind of `predict`)."""
