"""``python -m chirl.bench DOMAIN ...``: ``chirl bench`` without the ``chirl`` entry point."""

from chirl.bench._cli import main

raise SystemExit(main())
