"""Tests of loop_core.commands."""
