"""What a user runs: the command line, the report, AFM images, plots."""
