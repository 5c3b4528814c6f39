"""Conversions used at the edges (plots, tables, the network API); SI everywhere inside."""

#: Pascals per psi.
PSI = 6894.757293168
