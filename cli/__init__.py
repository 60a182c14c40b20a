"""carf's command line (installed as the package ``carf_cli``): thin wrappers that parse, call, print."""
