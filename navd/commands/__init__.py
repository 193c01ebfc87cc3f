"""The ``navd`` commands, one module each with ``add_subparser(subparsers)``; ``navd.cli`` lists them."""
