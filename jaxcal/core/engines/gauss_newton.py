"""`GaussNewton`: optimistix's Gauss–Newton, the linear solves by `NormalCholesky`."""

import optimistix as optx

from .optimistix import NormalCholesky, _Builtin


class GaussNewton(_Builtin):
    name = "gn"

    def solver(self):
        return optx.GaussNewton(rtol=self.rtol, atol=self.atol, linear_solver=NormalCholesky())
