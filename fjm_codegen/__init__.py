"""fjm-codegen: flexible-joint arm + motion task -> verified C controller.

The pipeline, one module per stage::

    config -> model -> constraints -> law (pinv) -> emit -> harness -> verify
"""

__version__ = "0.1.0"
