"""`BFGS`: optimistix's BFGS on ½ Σ r² of the compressed residuals (through
`optx.least_squares`, which gives exactly the steps of `optx.minimise` on that sum)."""

from .optimistix import _Builtin


class BFGS(_Builtin):
    name = "bfgs"

    def solver(self):
        import optimistix as optx

        return optx.BFGS(rtol=self.rtol, atol=self.atol)
