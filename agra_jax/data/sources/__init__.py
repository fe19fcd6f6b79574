"""Dataset readers behind one random-access episode interface (``base.Source``)."""
