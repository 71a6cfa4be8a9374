"""`decompgrind zenoh ...`: the zenoh CLI (zenoh-cli) with two changes.

zenoh-cli's own ``get`` and ``liveliness get`` print nothing and exit 0 when
nobody answers, so a script (or a person) cannot tell a silent key from an
empty answer. Here they say so on stderr and exit 1; an error reply exits 1
too. Everything else, options included, is zenoh-cli's as installed: its
``main()`` runs with these two subcommands replaced. The project's
``msgpack`` decoder (shared/codec.py, an entry point of this package) is
loaded by zenoh-cli itself; ``--line '{key} {value}'`` puts the key before
each value.

    decompgrind zenoh --mode client --connect tcp/127.0.0.1:7447 get -s 'grind/cell0/nobody/status' --decoder msgpack
    -> zenoh get: grind/cell0/nobody/status: no reply (nobody answers this key), exit status 1
"""
from __future__ import annotations

import sys


def _counting_get(zenoh_cli):
    def get(session, config, parser, args) -> None:
        encoder = zenoh_cli.ENCODERS[args.encoder]
        payload = encoder(args.selector, args.value) if args.value is not None else None
        answered = errors = 0
        for response in session.get(args.selector, payload=payload):
            if response.ok:
                answered += 1
                zenoh_cli._print_sample_to_stdout(response.ok, args.line, args.decoder)
            else:
                errors += 1
                text = response.err.payload.to_bytes().decode("utf-8", "replace")
                try:
                    from decompgrind.shared import codec
                    text = str(codec.decode(response.err.payload.to_bytes()).get("error", text))
                except Exception:
                    pass
                print(f"zenoh get: {args.selector}: error reply: {text}", file=sys.stderr)
        if not answered and not errors:
            print(f"zenoh get: {args.selector}: no reply (nobody answers this key)", file=sys.stderr)
        if errors or not answered:
            sys.exit(1)
    return get


def _counting_liveliness_get(zenoh_cli):
    def liveliness_get(session, config, parser, args) -> None:
        alive = 0
        for response in session.liveliness().get(args.key, timeout=args.timeout):
            if response.ok:
                alive += 1
                zenoh_cli._print_liveliness_to_stdout(str(response.ok.key_expr), "ALIVE")
        if not alive:
            print(f"zenoh liveliness get: {args.key}: no token alive", file=sys.stderr)
            sys.exit(1)
    return liveliness_get


def main(argv: list[str]) -> int:
    import zenoh_cli
    # zenoh-cli's main() binds its subcommands by these module names when it
    # builds its parser, so replacing them here is all it takes
    zenoh_cli.get = _counting_get(zenoh_cli)
    zenoh_cli.liveliness_get = _counting_liveliness_get(zenoh_cli)
    old_argv = sys.argv
    sys.argv = ["zenoh", *argv]
    try:
        zenoh_cli.main()
    finally:
        sys.argv = old_argv
    return 0
