from bellabot.services.cli.main import main

main()
