"""The scanning station: the staged pipeline, the operator's console, the timing report, the demo and the command line."""
