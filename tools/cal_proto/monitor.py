"""stub"""

def cmd_monitor(args):
    raise NotImplementedError
