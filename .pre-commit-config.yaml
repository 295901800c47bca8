# The checks of `make lint`, before each commit: `pip install pre-commit` (in the project's
# .venv, which `make setup` makes), then `pre-commit install`. The hooks are local and run
# the .venv's own ruff and mypy, so pre-commit downloads nothing; CI runs `make` instead.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check .
        language: system
        pass_filenames: false
        always_run: true
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check .
        language: system
        pass_filenames: false
        always_run: true
      - id: mypy
        name: mypy (bpp/ and services/)
        entry: .venv/bin/python -m mypy
        language: system
        pass_filenames: false
        always_run: true
