"""``python -m sb3_qprop.zoo SCRIPT [ARGS]``: rl-zoo3's scripts with QProp registered (see :mod:`sb3_qprop.zoo`)."""

from sb3_qprop.zoo import main

if __name__ == "__main__":
    main()
