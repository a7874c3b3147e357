HELP = "segment (not there yet)"


def add_arguments(p):
    pass


def run(args):
    print("jaxcal segment: not there yet")
    return 0
