"""flows: Prefect flows that orchestrate oscd's stages, and the `oscd` command line."""
