"""The paper's Tables III–VI (no obstacle): train rows × test columns, (mean, std).

Typed from ../shared/paper/GDM-Net.txt for side-by-side comparison in the
experiment report; nothing is tuned to them.
"""

from __future__ import annotations

ORDER = ("very_unstable", "moderately_unstable", "slightly_unstable", "neutral", "moderately_stable", "very_stable")


def _t(rows):
    return {tr: {te: v for te, v in zip(ORDER, row)} for tr, row in zip(ORDER, rows)}


REWARD = _t([
    [(7.41, .396), (6.04, .407), (0.21, 2.447), (-1.71, .905), (-1.49, .990), (-1.34, 1.142)],
    [(1.97, 2.288), (6.27, .202), (-2.27, .288), (-3.09, .114), (-3.09, .208), (-3.13, .238)],
    [(-2.12, .056), (-2.39, .100), (3.12, .277), (-2.58, .133), (-2.47, .258), (-2.21, .496)],
    [(0.99, .491), (0.89, .520), (0.79, .382), (1.09, .415), (1.40, .440), (1.46, .509)],
    [(2.18, .260), (1.56, .269), (0.51, .570), (0.68, .430), (0.94, .467), (1.02, .637)],
    [(-0.92, 1.752), (1.02, 1.291), (0.89, .646), (1.03, .664), (1.04, .823), (1.20, .714)],
])
UNCERTAINTY = _t([
    [(.51, .023), (.39, .032), (.52, .305), (.60, .124), (.62, .127), (.61, .142)],
    [(.58, .186), (.38, .021), (.65, .070), (.65, .045), (.66, .064), (.69, .109)],
    [(.88, .004), (.82, .013), (.08, .015), (.66, .034), (.69, .045), (.69, .068)],
    [(.13, .098), (.16, .090), (.13, .037), (.12, .058), (.16, .059), (.19, .068)],
    [(.29, .033), (.19, .028), (.19, .058), (.15, .043), (.18, .047), (.21, .082)],
    [(.70, .204), (.29, .212), (.12, .094), (.14, .083), (.18, .094), (.20, .066)],
])
UNIQUE_CELLS = _t([
    [(75.01, .089), (74.74, 2.466), (49.04, 27.618), (34.37, 13.275), (35.62, 13.543), (36.37, 14.920)],
    [(51.00, 18.841), (76.00, 0.0), (24.24, 3.862), (15.94, 1.853), (15.62, 3.329), (14.86, 3.488)],
    [(18.00, 0.0), (18.00, 0.0), (76.00, 0.0), (23.10, 1.907), (23.60, 3.539), (26.39, 6.590)],
    [(63.54, 7.288), (65.36, 8.537), (70.11, 5.381), (75.24, 3.699), (74.73, 3.687), (73.90, 4.847)],
    [(73.69, 3.000), (73.69, 3.450), (67.89, 7.552), (72.67, 5.182), (72.62, 5.191), (71.12, 7.736)],
    [(32.63, 19.964), (66.87, 18.575), (70.54, 9.109), (73.37, 7.469), (71.44, 9.377), (72.19, 6.698)],
])
MSE = _t([
    [(3.65, .190), (3.38, .426), (6.34, 4.078), (9.09, 2.756), (10.80, 3.300), (12.36, 4.322)],
    [(3.29, 1.484), (2.74, .400), (6.80, 1.135), (10.37, 1.499), (12.21, 2.171), (14.84, 4.090)],
    [(6.28, .228), (8.00, .409), (0.14, .080), (10.10, .960), (13.10, 1.496), (15.65, 2.359)],
    [(0.25, .468), (0.47, .370), (0.55, .365), (0.95, 1.129), (1.49, 1.208), (2.18, 1.520)],
    [(0.51, .108), (0.41, .108), (0.59, .350), (0.79, .388), (1.39, .665), (2.49, 2.137)],
    [(4.44, 2.316), (1.30, 2.509), (0.45, 1.210), (0.88, 1.381), (1.49, 1.966), (2.02, 1.357)],
])
TABLES = {"reward": REWARD, "uncertainty": UNCERTAINTY, "unique_cells": UNIQUE_CELLS, "mse": MSE}
TABLE_NAMES = {"reward": "III", "uncertainty": "IV", "unique_cells": "V", "mse": "VI"}

# The paper's aggregate claims "in all gas types tested" (abstract and Sec. V, Figs. 4 and 7): how much
# better GDM-Net is than each baseline, in per cent, by the paper's formula (experiment_report.improvement).
# Sec. V gives no figure for the final uncertainty without the obstacle (greedy's was always lower there).
HEADLINE = {
    "plain": {"reward": {"greedy": 62, "random": 151}, "mse": {"greedy": 47, "random": 345}},
    "obstacle": {"reward": {"greedy": 29, "random": 117}, "uncertainty": {"greedy": 8, "random": 61},
                 "mse": {"greedy": 14, "random": 171}},
}

# On how many of the six types the paper's policy beat greedy without the obstacle (Sec. V, Fig. 4): "five out
# of six tested gas types in terms of reward, and in four gas types in terms of the final MSE".  It gives no
# such count with the obstacle.
TYPES_BETTER_THAN_GREEDY = {"plain": {"reward": 5, "mse": 4}}
