"""Stage: reports. The paper's section 4 reproduced or any config's tasks (runs, figures, markdown, report), and the fast-law comparison."""
