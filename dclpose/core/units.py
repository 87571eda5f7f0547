"""Unit constants, written once. Metres inside the code, millimetres only in BOP files and where the
API names them (dclpose/core/__init__.py states the conventions)."""

MM_PER_M = 1000.0
