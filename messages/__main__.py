"""``python -m dmpc.messages --schema``: print the JSON schema of every bus message."""

import argparse

from .schema import message_json_schema


def main() -> None:
    parser = argparse.ArgumentParser(prog="python -m dmpc.messages", description="The dmpc bus contract.")
    parser.add_argument("--schema", action="store_true", help="print the JSON schema of every message")
    args = parser.parse_args()
    if args.schema:
        print(message_json_schema())
    else:
        parser.print_help()


if __name__ == "__main__":
    main()
