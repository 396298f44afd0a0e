"""The ``swarmctl`` command line: one thin module per command group, one error boundary."""
