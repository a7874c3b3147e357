"""One module per `jaxcal` subcommand: `HELP`, `add_arguments(parser)`, `run(args)`."""
