"""Shared test setup: run from the repo root so relative run folders land in tmp dirs."""

import os

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
