"""LOOP's test suite: a package that mirrors loop_core (docs/architecture.md, "Layout and
ownership"), so that test files in different folders may share a name and the helpers are
imported as ``tests.<helper>``."""

from pathlib import Path

#: the folder of the suite, and the checkout that holds it
TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
#: the plugin of docs/plugins.md (a distribution of its own): the tests that import
#: ``loop_fcos_tiny`` put it on ``sys.path``
FIXTURE_PLUGIN = TESTS / "fixture_plugin"
