"""``python -m itkbiomech.cli``, the same as ``python -m itkbiomech`` and the ``itkbiomech`` script."""

import sys

from . import main

sys.exit(main())
