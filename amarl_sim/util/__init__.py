"""Utilities every layer may use: errors, atomic cache files, YAML reading, output folders,
quiet native output and interrupts. Nothing here knows the plant, the robots or the methods."""
