from ematch_jax.cli import main

raise SystemExit(main())
