"""One module per `needle` subcommand: each has add_arguments(parser) and main(args) -> int."""
