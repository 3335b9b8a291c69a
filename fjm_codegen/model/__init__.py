"""Stage 2: the symbolic model: the arm's dynamics, the servo constraint (23) and (22) by AD, the workspace, the full flexible plant."""
