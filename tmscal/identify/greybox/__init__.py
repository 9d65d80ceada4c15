"""``kind = "greybox"``: Vermillion's two-step identification of the engine-dyno TMS.

Modules: :mod:`.recipe` (the recipe schema), :mod:`.steady` (steady-state detection), :mod:`.lsq`
(bounded least squares, intervals, identifiability), :mod:`.exchanger`, :mod:`.heater`,
:mod:`.engine` (the component steps), :mod:`.loop` (the whole loop at steady state),
:mod:`.pipeline` (the steps in order, refinement, validation), :mod:`.runner` and :mod:`.report`.
"""

from tmscal.identify.greybox import recipe, runner  # noqa: F401  (register the kind and its runner)
