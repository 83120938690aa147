//! The filter's diagnostics, each a `rodloop diag` subcommand.
