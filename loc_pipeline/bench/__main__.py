"""``python -m loc_pipeline.bench [--scale | --peer hloc DIR] ...``: the kernel and match-stage benchmark, with
``--scale`` the map-size benchmark, with ``--peer`` the nearest-neighbour kernel against an hloc checkout."""
import sys

if "--peer" in sys.argv[1:]:
    from .peer import main
    sys.exit(main(sys.argv[1:]))

if "--scale" in sys.argv[1:]:
    from .scale import main
    sys.exit(main([a for a in sys.argv[1:] if a != "--scale"]))
from .kernels import main

sys.exit(main())
