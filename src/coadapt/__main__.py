from coadapt.cli import main

main()
