#pragma once
/// The run plots (plots/*.png) are drawn by the shared plotting module.
#include "semservo/io/plot.hpp"

namespace semservo::tasks {

using io::PlotOptions;
using io::PlotSeries;
using io::write_plot_png;

}  // namespace semservo::tasks
