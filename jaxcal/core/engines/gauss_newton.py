"""`GaussNewton`: optimistix's Gauss–Newton, the linear solves by `NormalCholesky`."""

from .optimistix import _Builtin


class GaussNewton(_Builtin):
    name = "gn"

    def solver(self):
        import optimistix as optx

        from .normal_cholesky import NormalCholesky

        return optx.GaussNewton(rtol=self.rtol, atol=self.atol, linear_solver=NormalCholesky())
