"""fjm-codegen: flexible-joint arm + motion task -> verified C controller.

The pipeline, one package per stage (imports flow down this order only)::

    config -> model -> law -> codegen -> check -> sim -> design -> ident -> target -> reports -> cli

``config`` reads and validates the TOML; ``model`` derives the arm's dynamics,
the servo constraint and the full flexible plant symbolically; ``law`` builds
the U-K law once (slow + fast, pseudo-inverse, the stateful controller's
estimator); ``codegen`` prints it as C and compiles it; ``check`` holds the
independent NumPy reference and verifies the C against it; ``sim`` closes the
loop (one loop engine, one scenario value, verdicts); ``design`` sweeps and
tunes gains on the engine; ``ident`` identifies an arm from a log; ``target``
runs the C on a microcontroller under QEMU; ``reports`` writes the paper's
section 4 and comparisons; ``cli`` is the ``fjm-codegen`` command.
"""

__version__ = "0.1.0"
