"""``python -m qwm_newton.cli``: the ``qwm`` console script (what ``qwm train --gpus N`` re-launches under torch.distributed.run)."""

import sys

from qwm_newton.cli.app import main

sys.exit(main())
