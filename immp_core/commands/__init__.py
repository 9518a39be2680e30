"""The `immp` command's core verbs, one module each, each with `register(subparsers)`."""
