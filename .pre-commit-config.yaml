# pre-commit install   # then ruff checks and formats every commit (the same checks as .ci/run)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.7
    hooks:
      - id: ruff
        args: [--fix]
      - id: ruff-format
