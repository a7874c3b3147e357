HELP = "capture (not there yet)"


def add_arguments(p):
    pass


def run(args):
    print("jaxcal capture: not there yet")
    return 0
