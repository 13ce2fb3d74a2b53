"""``python -m loc_pipeline.bench [--scale | --pruner-cost | --gpu-check | --peer hloc DIR [--e2e]] ...``: the
kernel and match-stage benchmark, with ``--scale`` the map-size benchmark, with ``--pruner-cost`` the pruners' steps
on real features, with ``--gpu-check`` the report of a CUDA machine, with ``--peer`` the nearest-neighbour kernel
against an hloc checkout, with ``--peer`` and ``--e2e`` the whole pipeline against hloc's on a Strecha split."""

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import sys

if "--peer" in sys.argv[1:] and "--e2e" in sys.argv[1:]:
    from .e2e import main
    sys.exit(main(sys.argv[1:]))

if "--peer" in sys.argv[1:]:
    from .peer import main
    sys.exit(main(sys.argv[1:]))

if "--pruner-cost" in sys.argv[1:]:
    from .pruner_cost import main
    sys.exit(main([a for a in sys.argv[1:] if a != "--pruner-cost"]))

if "--gpu-check" in sys.argv[1:]:
    from .gpu_check import main
    sys.exit(main([a for a in sys.argv[1:] if a != "--gpu-check"]))

if "--scale" in sys.argv[1:]:
    from .scale import main
    sys.exit(main([a for a in sys.argv[1:] if a != "--scale"]))
from .kernels import main

sys.exit(main())
