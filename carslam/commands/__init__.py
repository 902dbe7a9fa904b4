"""One module per ``carslam`` subcommand: ``add_subparser(subparsers)`` and ``_do_<cmd>(args)``."""
