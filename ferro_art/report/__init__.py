"""Reports (`ferro-art report KIND ...`): each kind is a module here with

    add_arguments(parser)   # its own flags, beside the common PRESET / --out / --arch
    run(args) -> int        # writes CSV / PNG / markdown into args.out, prints a table

KINDS maps the kind's name to its module; modules are imported only when that kind runs.
"""
KINDS = {
    "magnetization": "ferro_art.report.magnetization",
    "stability": "ferro_art.report.stability",
    "accuracy": "ferro_art.report.accuracy",
    "look": "ferro_art.report.look",
}
