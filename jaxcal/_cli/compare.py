HELP = "compare (not there yet)"


def add_arguments(p):
    pass


def run(args):
    print("jaxcal compare: not there yet")
    return 0
