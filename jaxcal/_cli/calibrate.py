HELP = "calibrate (not there yet)"


def add_arguments(p):
    pass


def run(args):
    print("jaxcal calibrate: not there yet")
    return 0
