from vlmagent.cli import main

main()
