"""The `facescan` subcommands, one module per group; `facescan.station.cli` assembles them."""
