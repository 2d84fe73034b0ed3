"""A plugin module that fails at import, like a third-party plugin with a missing dependency."""

import kgtest_missing_dependency  # noqa: F401
