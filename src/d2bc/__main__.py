"""`python -m d2bc ...` (what torchrun runs: `torchrun --nproc-per-node N -m d2bc train ...`)."""

from d2bc.cli import main

raise SystemExit(main())
