"""The ``smctrack`` command (``python -m smctrack``): its SIGINT / SIGTERM handler first
(:mod:`smctrack.signals`), then the command line (:mod:`smctrack.cli`)."""


def main() -> None:
    from .signals import run

    def command_line() -> None:
        from .cli import main as group

        group(prog_name="smctrack")

    run(command_line)


if __name__ == "__main__":
    main()
