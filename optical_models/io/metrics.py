"""Image error metrics, one implementation for compare, fit, bench and the benchmarks.

    RMSE     = sqrt(mean((x - ref)^2))                       over all pixels and channels
    relMSE   = mean((x - ref)^2 / (ref^2 + 1e-2))            (the usual rendering relative MSE)
    PSNR     = 10 log10(peak^2 / MSE), peak = max(ref)       in dB
"""
import numpy as np


def rmse(x, ref):
    return float(np.sqrt(np.mean((np.asarray(x, np.float64) - ref) ** 2)))


def rel_mse(x, ref):
    ref = np.asarray(ref, np.float64)
    return float(np.mean((np.asarray(x, np.float64) - ref) ** 2 / (ref ** 2 + 1e-2)))


def psnr(x, ref):
    mse = np.mean((np.asarray(x, np.float64) - ref) ** 2)
    peak = float(np.max(ref)) or 1.0
    return float("inf") if mse == 0 else float(10 * np.log10(peak ** 2 / mse))


def metrics(x, ref):
    return {"rmse": rmse(x, ref), "rel_mse": rel_mse(x, ref), "psnr_db": psnr(x, ref)}
