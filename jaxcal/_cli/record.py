HELP = "record (not there yet)"


def add_arguments(p):
    pass


def run(args):
    print("jaxcal record: not there yet")
    return 0
