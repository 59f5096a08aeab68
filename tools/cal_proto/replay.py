"""stub"""

def cmd_replay(args):
    raise NotImplementedError
