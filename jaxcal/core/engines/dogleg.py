"""`Dogleg`: optimistix's Dogleg trust region, the linear solves by `NormalCholesky`."""

from .optimistix import _Builtin


class Dogleg(_Builtin):
    name = "dogleg"

    def solver(self):
        import optimistix as optx

        from .normal_cholesky import NormalCholesky

        return optx.Dogleg(rtol=self.rtol, atol=self.atol, linear_solver=NormalCholesky())
