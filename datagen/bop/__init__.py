"""BOP dataset files: writing, reading and (later) validating."""
