# pre-commit install   (then `ruff check` runs on the staged Python files of every commit)
# The hook runs the ruff of the environment (`pip install -e '.[test]'` brings it), configured in
# pyproject.toml [tool.ruff]; the whole tree: `ruff check .`
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types_or: [python, pyi]
        require_serial: true
