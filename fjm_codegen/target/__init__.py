"""Stage: microcontroller targets. Cortex-M4F and Cortex-M7: cross-compilation, footprint, runs under QEMU, costs.

Controllers are built with the GNU Arm toolchain for a core of :data:`CPUS`:
by default a Cortex-M4F (:data:`CPU_FLAGS`: single-precision FPU, hard-float
ABI) on QEMU's ``mps2-an386`` board, or a Cortex-M7 with the double-precision
FPU (:data:`CORTEX_M7`, ``-mfpu=fpv5-d16``) on ``mps2-an500``. They run inside
a small firmware (``templates/firmware_*.j2``) that evaluates them at states
the host writes into a generated table and prints the exact bits of every
torque over semihosting.

Instruction counts come from QEMU's ``-icount shift=0``, under which virtual
time advances by one nanosecond per instruction: SysTick, clocked from the
core clock, then counts instructions in a fixed ratio that the firmware
calibrates against a loop of known length. The counts are exact and repeat
from run to run; they are instructions, not cycles.

Float builds are checked against an error budget (:func:`float_budget`)
derived from the rounding of the inputs and of the law's torque-sized
intermediates, both amplified by the stiff joint's fast loop; double builds
must match the reference to :data:`DOUBLE_TOLERANCE` and the host's double
build to :data:`DOUBLE_HOST_TOLERANCE`. Host costs (:func:`host_cost`) need
valgrind.
"""

# The package is also the targets' public API: each name lives in the module that does that part.
# ruff: noqa: F401
from fjm_codegen.target.cases import (
    CUTOFF_MARGIN,
    DOUBLE_HOST_TOLERANCE,
    DOUBLE_TOLERANCE,
    ERROR_CASES,
    FLOAT_BUDGET_FACTOR,
    FLOAT_UNIT_ROUNDOFF,
    INVALID_PARAMETER,
    MIN_STEP_UNCLIPPED_FRACTION,
    MIN_UNCLIPPED_FRACTION,
    NONFINITE_INPUT,
    Cases,
    fast_gain,
    float_budget,
    input_sensitivity,
    make_cases,
    unclipped_needed,
)
from fjm_codegen.target.checks import (
    RUNTIME_COST_GOAL,
    TargetCheck,
    baked_baseline,
    check_float_on_host,
    check_on_target,
    shared_libm_runs,
)
from fjm_codegen.target.cost import (
    Footprint,
    HostCost,
    call_graph,
    find_cycles,
    footprint,
    host_cost,
    worst_stack,
)
from fjm_codegen.target.firmware import (
    TargetRun,
    build_firmware,
    parse_output,
    run_on_target,
    write_image_files,
)
from fjm_codegen.target.steps import (
    STEP_DOUBLE_TOLERANCE,
    STEP_DROPOUT,
    STEP_FLOAT_TOLERANCE,
    StepCases,
    StepCheck,
    StepRun,
    build_step_firmware,
    check_steps_on_target,
    emit_loop_task,
    make_step_cases,
    parse_step_output,
    reference_steps,
    run_steps_on_host,
    step_payload,
)
from fjm_codegen.target.toolchain import (
    ARM_CC,
    CORTEX_M4F,
    CORTEX_M7,
    CPU_FLAGS,
    CPUS,
    FLOAT_CFLAGS,
    HEAP_SYMBOLS,
    QEMU,
    QEMU_ARGS,
    QEMU_TIMEOUT,
    TARGET_CFLAGS,
    TOOLS,
    Cpu,
    TargetError,
    compile_object,
    controller_cflags,
    cpu_named,
    emit_task,
    load_emitted,
    missing_tools,
    run_qemu,
    write_sources,
)
