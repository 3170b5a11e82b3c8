from reloc.cli.main import main

main()
