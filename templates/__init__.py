"""Jinja2 templates of the emitted C (a package so that wheels carry them)."""
