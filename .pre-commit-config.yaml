# pre-commit install   (once per clone; then ruff runs on every commit)
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8
    hooks:
      - id: ruff
  - repo: local
    hooks:
      - id: quick-lane
        name: quick test lane (unit tests on small inputs)
        entry: bash scripts/test.sh --quick -x
        language: system
        pass_filenames: false
        stages: [pre-push]
