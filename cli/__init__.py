"""The ``deictic`` command line: the top floor, importing the services and ``shared``.

Nothing below it imports it. ``cli.options`` holds the argument types and the
task and training options every subcommand shares; ``cli.main`` assembles the
parser; one module per group of subcommands holds their handlers, which import
what they need lazily so ``deictic tasks`` and ``--help`` stay fast.
"""
