# pre-commit (https://pre-commit.com): `pip install pre-commit && pre-commit install` runs these on
# every commit. Local hooks use the project venv's pinned ruff and mypy (make setup), so they need no
# network and agree with `make lint` and CI.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --fix
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format
        language: system
        types: [python]
      - id: mypy
        name: mypy
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
