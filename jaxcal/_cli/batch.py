HELP = "batch (not there yet)"


def add_arguments(p):
    pass


def run(args):
    print("jaxcal batch: not there yet")
    return 0
