"""The `facescan` subcommands, one module per group of commands; `facescan.station.cli` assembles them."""
