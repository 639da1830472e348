"""``python3 -m hil.uml -- CMD``: the same as ``hil vcan-run -- CMD``."""
import sys

from hil.commands.vcan_run import main

sys.exit(main())
