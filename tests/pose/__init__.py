"""Tests of loop_core.pose."""
