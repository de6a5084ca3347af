"""The one error type of file problems: a one-line message, path first."""

__all__ = ["InputError"]


class InputError(ValueError):
    """A problem with a file the user gave us; the message is one line, path first."""

    def __init__(self, path, problem=None):
        # One argument (a ready message) keeps pickling and ad-hoc use working.
        self.path = str(path)
        self.problem = None if problem is None else " ".join(str(problem).split())
        super().__init__(self.path if problem is None else f"{self.path}: {self.problem}")
