HELP = "demo (not there yet)"


def add_arguments(p):
    pass


def run(args):
    print("jaxcal demo: not there yet")
    return 0
