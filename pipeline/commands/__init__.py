"""One module per ``rowpilot`` subcommand: ``add_parser(sub)`` and ``run(args)``."""
