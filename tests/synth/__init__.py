"""Tests of loop_core.synth."""
