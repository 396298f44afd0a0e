"""Helpers shared by test modules in several folders, imported by name (``import swarmctl_testing.flying``).

pyproject's ``[tool.pytest.ini_options] pythonpath`` puts tests/ on ``sys.path``; the package name is unique so
it cannot be mistaken for the repository's ``sitl/`` folder or for ``swarmctl`` itself.
"""
