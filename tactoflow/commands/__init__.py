"""CLI verbs beyond the core ones. Each module defines ``add_commands(subparsers)``.

Keep imports at the top of these modules light (argparse only); import the science
inside the verb's function.
"""
