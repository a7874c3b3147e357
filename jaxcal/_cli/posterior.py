HELP = "posterior (not there yet)"


def add_arguments(p):
    pass


def run(args):
    print("jaxcal posterior: not there yet")
    return 0
