from flightd.cli import main

raise SystemExit(main())
