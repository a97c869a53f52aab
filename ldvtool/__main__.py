from ldvtool.cli.main import main

main()
