from bellabot.services.cli import main

main()
