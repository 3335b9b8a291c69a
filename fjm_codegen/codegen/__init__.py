"""Stage 4: C emission from the law's instruction list through the templates, and the harness that compiles and loads it."""
