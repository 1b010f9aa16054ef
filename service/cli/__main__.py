"""``python -m service.cli``: the same as the ``scanfuse`` console script."""

from service.cli import main

raise SystemExit(main())
