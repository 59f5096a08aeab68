"""stub"""

def cmd_sniff(args):
    raise NotImplementedError
