"""Tests of the pages that run (README.md and docs/)."""
