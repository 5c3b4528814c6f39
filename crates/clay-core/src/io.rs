//! The data exchanged between a device and the control stack, as contiguous arrays.

/// Coordinates of one pin: `x` is the column, `y` the row, `(0, 0)` at the lower left
/// seen from the top-front (thesis Fig. 3.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PinCoord {
    /// Column index, 0-based.
    pub x: usize,
    /// Row index, 0-based.
    pub y: usize,
}

impl PinCoord {
    /// Index of the pin in row-major arrays of a device with `cols` columns.
    pub fn index(self, cols: usize) -> usize {
        self.x + cols * self.y
    }

    /// The thesis' pin number: `1 + x + cols * y`.
    pub fn id(self, cols: usize) -> usize {
        1 + self.index(cols)
    }
}

/// What a controller sees in one tick. Arrays are row-major over pins (`index = x + cols * y`).
#[derive(Debug, Clone, PartialEq)]
pub struct Sensors {
    /// Device time of the sample, s.
    pub time_s: f64,
    /// Measured pin heights above the bottom stop, m (ADC-derived, quantised).
    pub heights_m: Vec<f64>,
    /// Measured supply-line pressure, Pa gauge.
    pub line_pressure_pa: f64,
}

impl Sensors {
    /// A zeroed sample for `pins` pins; allocate once, fill every tick.
    pub fn new(pins: usize) -> Self {
        Self {
            time_s: 0.0,
            heights_m: vec![0.0; pins],
            line_pressure_pa: 0.0,
        }
    }
}

/// What the control stack sends to the device in one tick.
#[derive(Debug, Clone, PartialEq)]
pub struct Commands {
    /// Signed duty of each row valve, fraction in [-1, 1]: positive connects the supply,
    /// negative the sink, magnitude is the PWM on-fraction.
    pub row_duty: Vec<f64>,
    /// Whether each column's control adapters are open (pins of that column can move).
    pub column_open: Vec<bool>,
    /// Duty of the supply line's inlet flow valve (pump side), fraction in [0, 1].
    pub supply_inlet_duty: f64,
    /// Duty of the supply line's outlet flow valve (vent side), fraction in [0, 1].
    pub supply_outlet_duty: f64,
    /// Whether the large source-selection valve from the regulator is open (the line then
    /// sits at the regulator's pressure; closed while a pressure controller regulates).
    pub supply_source_open: bool,
    /// Whether the large vent valve is open (dumps the line).
    pub supply_vent_open: bool,
}

impl Commands {
    /// The safe state: every row valve closed (duty 0), every column sealed, the supply line
    /// on its regulator (source valve open, flow valves and vent closed).
    pub fn safe(rows: usize, cols: usize) -> Self {
        Self {
            row_duty: vec![0.0; rows],
            column_open: vec![false; cols],
            supply_inlet_duty: 0.0,
            supply_outlet_duty: 0.0,
            supply_source_open: true,
            supply_vent_open: false,
        }
    }

    /// Row duties and column states as given, the supply line on its regulator.
    pub fn rows_and_columns(row_duty: Vec<f64>, column_open: Vec<bool>) -> Self {
        Self {
            row_duty,
            column_open,
            ..Self::safe(0, 0)
        }
    }

    /// Enter the safe state in place, without allocating.
    pub fn make_safe(&mut self) {
        self.row_duty.fill(0.0);
        self.column_open.fill(false);
        self.supply_inlet_duty = 0.0;
        self.supply_outlet_duty = 0.0;
        self.supply_source_open = true;
        self.supply_vent_open = false;
    }

    /// Whether every value is one a device may be sent: row duties finite in [-1, 1], supply
    /// duties finite in [0, 1].
    pub fn is_valid(&self) -> bool {
        let supply = |d: f64| d.is_finite() && (0.0..=1.0).contains(&d);
        self.row_duty.iter().all(|d| d.is_finite() && d.abs() <= 1.0)
            && supply(self.supply_inlet_duty)
            && supply(self.supply_outlet_duty)
    }

    /// Copy another command set of the same shape, without allocating.
    /// Returns `false` (and copies nothing) if the shapes differ.
    pub fn copy_from(&mut self, other: &Commands) -> bool {
        if self.row_duty.len() != other.row_duty.len() || self.column_open.len() != other.column_open.len() {
            return false;
        }
        self.row_duty.copy_from_slice(&other.row_duty);
        self.column_open.copy_from_slice(&other.column_open);
        self.supply_inlet_duty = other.supply_inlet_duty;
        self.supply_outlet_duty = other.supply_outlet_duty;
        self.supply_source_open = other.supply_source_open;
        self.supply_vent_open = other.supply_vent_open;
        true
    }
}
