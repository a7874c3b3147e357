"""`Dogleg`: optimistix's Dogleg trust region, the linear solves by `NormalCholesky`."""

import optimistix as optx

from .optimistix import NormalCholesky, _Builtin


class Dogleg(_Builtin):
    name = "dogleg"

    def solver(self):
        return optx.Dogleg(rtol=self.rtol, atol=self.atol, linear_solver=NormalCholesky())
