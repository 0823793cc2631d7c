from vtam.cli import main

main()
