from avatarkit.cli import main

main()
