# Oracle without delay: commands the weighted least-squares projection of the NCPA of the very
# frame the command acts on. Its residual is the fitting error (what the modes cannot represent).
name: fitting
