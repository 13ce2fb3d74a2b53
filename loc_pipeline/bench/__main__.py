"""``python -m loc_pipeline.bench [--scale] ...``: the kernel and match-stage benchmark, or with ``--scale`` the
map-size benchmark."""
import sys

if "--scale" in sys.argv[1:]:
    from .scale import main
    sys.exit(main([a for a in sys.argv[1:] if a != "--scale"]))
from .kernels import main

sys.exit(main())
