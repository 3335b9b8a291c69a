"""Identification: excitation design, least squares from a log, output-error refinement."""
