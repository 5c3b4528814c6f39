// Number fields as the page reads them: a field left empty, or holding what is not a finite
// number, is named ("height needs a number") and never read as 0; one outside its range says the
// range it takes, in the field's own unit.

/** A number typed in a field: an Error naming the field when it is empty or not a finite number
 * ("height needs a number": never read as 0), or outside the field's range (in the field's unit,
 * with the range it takes). */
export function readNumber(input: HTMLInputElement, name: string, unit = "", digits?: number): number {
  const raw = input.value.trim();
  const value = Number(raw);
  if (raw === "" || input.validity.badInput || !Number.isFinite(value)) throw new Error(`${name} needs a number`);
  const lo = input.min === "" ? -Infinity : Number(input.min);
  const hi = input.max === "" ? Infinity : Number(input.max);
  if (value < lo || value > hi) {
    const u = unit ? ` ${unit}` : "";
    const end = (v: number) => (Number.isFinite(v) ? (digits !== undefined ? v.toFixed(digits) : String(v)) : v > 0 ? "∞" : "−∞");
    throw new Error(`${name} = ${value}${u} is not allowed: it takes [${end(lo)}, ${end(hi)}]${u}`);
  }
  return value;
}
