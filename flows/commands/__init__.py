"""Command groups of the oscd CLI, one module each."""
