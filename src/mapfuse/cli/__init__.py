"""Command-line interface: thin layers that parse arguments, call one library function, write results."""
