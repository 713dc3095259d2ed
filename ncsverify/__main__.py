from ncsverify.cli import main

raise SystemExit(main())
