"""``python -m granjax``: the command line (:mod:`granjax.cli`)."""

import signal
import sys

if hasattr(signal, "pthread_sigmask"):
    # as in granjax.cli: a Ctrl-C during the imports reaches main()'s handler
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})

from .cli import main  # noqa: E402

sys.exit(main())
