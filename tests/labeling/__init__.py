"""Tests of loop_core.labeling."""
