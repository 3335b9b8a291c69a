"""Stage: the config. TOML -> validated, immutable values (arm, tasks, loop models); expressions; presets.

The values and the loader live in :mod:`fjm_codegen.config.schema`; the names a
user needs are here too: ``fjm_codegen.config.load(path)``,
``fjm_codegen.config.preset_path("paper")``.
"""

from fjm_codegen.config.schema import (  # noqa: F401
    Arm,
    Config,
    ConfigError,
    Gains,
    LoopModel,
    PinvOptions,
    Task,
    load,
    preset_path,
)
