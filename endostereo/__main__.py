from endostereo.cli import main

raise SystemExit(main())
