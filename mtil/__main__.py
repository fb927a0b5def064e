from mtil.cli import main

if __name__ == "__main__":
    main()
