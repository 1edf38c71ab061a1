"""``python -m torchrl_pcm.cli``: the same as the ``torchrl-pcm`` command."""

import sys

from torchrl_pcm.cli import main

sys.exit(main())
