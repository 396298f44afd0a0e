from swarmctl.cli.app import main

main()
