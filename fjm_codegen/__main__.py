import sys

from fjm_codegen.cli.main import main

sys.exit(main())
